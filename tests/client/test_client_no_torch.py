"""The client installs and runs without torch: its base dependencies hold no torch, and the whole package imports and
works in a fresh interpreter where importing torch (or the engine / server) raises."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[2]

_BLOCKED = ("torch", "torchvision", "omgs_engine", "omgs_server", "fastapi", "uvicorn", "transformers", "scipy")

_CHILD = r"""
import importlib, pkgutil, sys

BLOCKED = %r

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked in this test: {name}")
        return None

sys.meta_path.insert(0, Block())
import numpy as np
import omgs_client
from omgs_client import OmgsClient, open_source, CameraIntrinsics
names = [m.name for m in pkgutil.walk_packages(omgs_client.__path__, "omgs_client.")]
for n in names:
    importlib.import_module(n)
from omgs_client.encoding import encode_jpeg, decode_image
img = np.zeros((24, 32, 3), np.uint8); img[..., 1] = 180
assert decode_image(encode_jpeg(img, 80)).shape == (24, 32, 3)
from omgs_client.cli import main
try:
    main(["--help"])
except SystemExit as e:
    assert e.code == 0
leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
assert not leaked, leaked
print("imported", len(names), "modules without torch")
"""


def test_base_dependencies_have_no_torch():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = [re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower() for d in meta["dependencies"]]
    assert names and not {"torch", "torchvision", "gsplat", "transformers"} & set(names)
    assert meta["scripts"]["omgs-client"] == "omgs_client.cli:main"


def test_client_imports_and_runs_with_torch_blocked():
    out = subprocess.run([sys.executable, "-c", _CHILD % (_BLOCKED,)], capture_output=True, text=True, timeout=120,
                         cwd=REPO / "client")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "without torch" in out.stdout


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("OMGS_CLIENT_INSTALL_TEST") != "1",
                    reason="a real install into a fresh venv from the package index (about a minute); "
                           "set OMGS_CLIENT_INSTALL_TEST=1 to run it (CI)")
def test_fresh_venv_install_has_no_torch(tmp_path):
    """``pip install .`` (the base install, no extras) into a venv without system site packages: the client imports
    and runs, and torch is not installed."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", str(REPO)], check=True, timeout=900)
    code = ("import importlib.util as u, omgs_client; from omgs_client import OmgsClient, open_source; "
            "assert u.find_spec('torch') is None, 'torch got installed'; print('ok')")
    out = subprocess.run([str(py), "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr
    cli = subprocess.run([str(venv / "bin" / "omgs-client"), "--help"], capture_output=True, text=True, timeout=60)
    assert cli.returncode == 0 and "upload" in cli.stdout
