"""scripts/gpu_check.sh --dry-run: the GPU check's plumbing on the CPU (same steps, tiny sizes), and its JSON's shape.

The GPU run itself needs a CUDA machine; this test makes sure that when one is lent the script runs in one go: every
step starts, times itself and lands in the one JSON file, and the install is skipped.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STEPS = ["cuda_tests", "gsplat_parity", "bench_render", "mast3r", "server", "run_tum"]


def test_dry_run_writes_every_step(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable}
    env.pop("OUT", None)
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_check.sh"), "--dry-run", "--out", str(tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1300)
    path = tmp_path / "gpu_check.json"
    assert path.is_file(), proc.stdout + proc.stderr
    rec = json.loads(path.read_text())
    assert rec["kind"] == "gpu_check" and rec["dry_run"] is True and rec["device"] == "cpu"
    assert rec["install"] is None  # the dry run installs nothing
    assert list(rec["steps"]) == STEPS and set(rec["summary"]) == set(STEPS)
    for name in STEPS:
        step = rec["steps"][name]
        assert step["status"] == "ok", (name, step.get("error"), step.get("result"))
        assert step["seconds"] > 0 and step["limit_s"] > 0
    assert rec["ok"] is True and proc.returncode == 0, proc.stdout + proc.stderr
    s = rec["steps"]
    assert s["cuda_tests"]["result"]["tests"] >= 3  # the CUDA tests were collected (skipped on the CPU)
    parity = s["gsplat_parity"]["result"]
    assert parity["candidate"] == "torch" and all(all(sc["checks"].values()) for sc in parity["scenes"])
    assert set(parity["scenes"][0]["grads"]) == {"means", "quats", "scales", "opacities", "colors", "features",
                                                 "means2d"}
    assert [r["gaussians"] for r in s["bench_render"]["result"]["rows"]] == [200]
    assert s["mast3r"]["result"]["pose_check"]["pose_path_ok"] is True
    assert s["mast3r"]["result"]["output_shapes"]["view1.pts3d"][-1] == 3
    assert s["server"]["result"]["done"]["frames_received"] == 4
    assert "timings_ms" in s["run_tum"]["result"]

    # the docs' reader: a dry run is never a GPU figure; the same record marked as a GPU run gives its numbers
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import gpu_results
    finally:
        sys.path.pop(0)
    assert gpu_results.gpu_figures(path)["status"] == "never run"
    assert gpu_results.gpu_figures(tmp_path / "none.json")["status"] == "never run"
    rec["dry_run"] = False
    (tmp_path / "as_gpu.json").write_text(json.dumps(rec))
    fig = gpu_results.gpu_figures(tmp_path / "as_gpu.json")
    assert fig["status"] == "ok" and list(fig["render_ms"]) == [200] and fig["server"]["stream_fps"] > 0
    assert "| render 64x48, 200 Gaussians |" in gpu_results.markdown(fig)


def test_a_failing_step_does_not_stop_the_others(tmp_path, monkeypatch):
    """A step that raises is recorded with its error (status 'error'); the steps after it still run."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import gpu_check
    finally:
        sys.path.pop(0)
    monkeypatch.setenv("OMGS_GPU_CHECK_FAIL", "gsplat_parity")  # the driver's test hook: that step raises
    rec = gpu_check.run_all(tmp_path, dry=True, only=["gsplat_parity", "bench_render"], budget_s=200, install=None)
    parity = rec["steps"]["gsplat_parity"]
    assert parity["status"] == "error" and "injected failure" in parity["error"]
    assert rec["steps"]["bench_render"]["status"] == "ok" and rec["ok"] is False
    assert rec["steps"]["cuda_tests"] == {"status": "skipped", "reason": "not selected (--only)"}
    assert json.loads((tmp_path / "gpu_check.json").read_text())["summary"] == rec["summary"]


def test_gpu_engine_config_takes_the_mounted_models_and_names_the_stand_ins(tmp_path):
    """configs/gpu.yaml alone: gsplat with the CPU stand-ins; each paper model whose files are in the weights folder
    is switched on (SAM: the paper's ViT-H before ViT-B)."""
    import yaml

    from omgs_engine.config import load_config
    from omgs_engine.weights import status

    script = ROOT / "scripts" / "gpu_engine_config.py"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "server"), str(ROOT / "client")])}

    def write(weights: Path) -> tuple[str, dict]:
        out = tmp_path / f"{weights.name}.yaml"
        proc = subprocess.run([sys.executable, str(script), "--weights-dir", str(weights), "--out", str(out),
                               "--json"], env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        return out.read_text(), json.loads(proc.stdout)

    text, report = write(tmp_path / "empty")
    cfg = load_config(tmp_path / "empty.yaml")
    assert cfg.mapping.renderer == "gsplat" and cfg.mapping.device == "cuda"
    assert cfg.tracking.frontend == "classical" and cfg.semantics.segmenter == "graph"
    assert cfg.semantics.encoder == "none"
    assert "STAND-IN: classical" in text and "STAND-IN: graph" in text and report["masks"]["model"] is None

    w = tmp_path / "mounted"
    for row in status(w):  # an official-layout folder with MASt3R, SAM ViT-B and CLIP (empty files: names only)
        if row["name"] in ("mast3r", "sam-vit-base", "clip-vit-b16"):
            path = Path(row["path"])  # the file itself, or the model's folder
            for name in row["missing"]:
                p = path if path.name == name else path / name
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_bytes(b"")
    text, report = write(w)
    cfg = yaml.safe_load(text)
    assert cfg["tracking"]["frontend"] == "mast3r" and cfg["tracking"]["mast3r"]["checkpoint"].startswith("MASt3R")
    assert cfg["semantics"]["segmenter"] == "sam" and cfg["semantics"]["sam_path"] == "sam-vit-base"
    assert cfg["semantics"]["encoder"] == "clip" and "STAND-IN" not in text
    assert {r["model"] for r in report.values()} == {"mast3r", "sam-vit-base", "clip-vit-b16"}
