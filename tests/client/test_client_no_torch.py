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
    # the engine and server commands are installed too: through the shim that names the extra they need
    assert meta["scripts"]["omgs"] == "omgs_engine.entry:omgs"
    assert meta["scripts"]["omgs-server"] == "omgs_engine.entry:omgs_server"


def test_shim_knows_the_server_extra():
    """The shim's list of server-extra modules is the server extra of pyproject.toml, so a newly added dependency
    cannot fall through to a traceback unnoticed."""
    from omgs_engine.entry import SERVER_EXTRA_MODULES

    extra = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]["server"]
    names = {re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower() for d in extra}
    assert set(SERVER_EXTRA_MODULES) == names


# a fresh interpreter where the modules of the server extra are missing (ModuleNotFoundError, as in a client-only
# install), running one of the shim's commands; the shim module alone must import no third-party module
_SHIM_CHILD = r"""
import sys

MISSING = %r

class Missing:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in MISSING:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, Missing())
before = set(sys.modules)
import omgs_engine.entry as entry
heavy = sorted(m for m in set(sys.modules) - before
               if m.split(".")[0] in ("numpy", "pydantic", "yaml", "cv2", "omgs_server", "omgs_client")
               or m.split(".")[0] in MISSING)
assert not heavy, heavy
sys.exit(getattr(entry, %r)(%r))
"""


@pytest.mark.parametrize(("command", "argv", "missing"), [
    ("omgs", ["run", "--data", "synthetic:0", "--out", "{tmp}/out"], ("torch", "scipy", "skimage")),
    ("omgs_server", ["--port", "0", "--data-dir", "{tmp}/data"],
     ("torch", "fastapi", "uvicorn", "pydantic_settings")),
])
def test_engine_commands_name_the_extra_without_it(tmp_path, command, argv, missing):
    argv = [a.format(tmp=tmp_path) for a in argv]
    out = subprocess.run([sys.executable, "-c", _SHIM_CHILD % (missing, command, argv)], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    name = command.replace("_", "-")
    assert out.returncode == 2, out.stderr[-3000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert lines[0].startswith(f"{name}: needs the server extra (") and lines[0].endswith('pip install "omgs[server]"')
    assert lines[0].split("(")[1].split(" ")[0] in missing


def test_shim_passes_everything_else_through(capsys):
    """With the extra installed the shim is the command itself; a missing module outside the extra still raises."""
    from omgs_engine import entry

    assert entry.omgs(["config", "--set", "seed=3"]) == 0
    assert "seed: 3" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        entry.omgs_server(["--help"])
    assert exc.value.code == 0 and "omgs-server" in capsys.readouterr().out
    assert entry.missing_extra_module(ModuleNotFoundError("x", name="torch.nn")) == "torch"
    assert entry.missing_extra_module(ModuleNotFoundError("x", name="gsplat")) is None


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
    and runs, torch is not installed, and ``omgs`` / ``omgs-server`` say which extra they need."""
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
    # the engine and server commands are installed as well: one line naming the extra, exit 2, no traceback
    for argv in (["omgs", "run", "--data", "synthetic:0", "--out", str(tmp_path / "out")],
                 ["omgs-server", "--port", "0", "--data-dir", str(tmp_path / "data")]):
        cmd = subprocess.run([str(venv / "bin" / argv[0]), *argv[1:]], capture_output=True, text=True, timeout=120,
                             cwd=tmp_path)
        lines = cmd.stderr.strip().splitlines()
        assert cmd.returncode == 2 and len(lines) == 1, cmd.stderr[-3000:]
        assert lines[0].startswith(f"{argv[0]}: needs the server extra (") and 'pip install "omgs[server]"' in lines[0]
