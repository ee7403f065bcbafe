"""The ``omgs`` and ``omgs-server`` console commands, as installed by every install of the package.

The base install (``pip install .``) is the client alone: it installs these two commands but not what they run on
(torch, FastAPI, ...: the ``server`` extra). Each command here imports its real ``main`` only when run; when a module
of the server extra is missing, it says so in one line, naming the extra to install, and exits 2 instead of ending in
a ``ModuleNotFoundError`` traceback. This module imports nothing but the standard library.
"""

from __future__ import annotations

import importlib
import sys

INSTALL_HINT = 'pip install "omgs[server]"'

# the server extra of pyproject.toml: distribution name -> the top-level module it installs
SERVER_EXTRA_MODULES = {
    "torch": "torch",
    "scipy": "scipy",
    "scikit-image": "skimage",
    "pydantic-settings": "pydantic_settings",
    "safetensors": "safetensors",
    "plyfile": "plyfile",
    "fastapi": "fastapi",
    "uvicorn": "uvicorn",
    "fastapi-offline": "fastapi_offline",
    "prometheus-client": "prometheus_client",
    "transformers": "transformers",
    "matplotlib": "matplotlib",
    "pillow": "PIL",
    "sentencepiece": "sentencepiece",
    "protobuf": "google",
    "threadpoolctl": "threadpoolctl",
}
_EXTRA_MODULES = frozenset(SERVER_EXTRA_MODULES.values())


def missing_extra_module(exc: ModuleNotFoundError) -> str | None:
    """The server-extra module whose absence ``exc`` reports, or None when it is about another module."""
    root = (exc.name or "").partition(".")[0]
    return root if root in _EXTRA_MODULES else None


def _run(command: str, module: str, argv: list[str] | None) -> int:
    try:
        return importlib.import_module(module).main(argv)
    except ModuleNotFoundError as exc:
        missing = missing_extra_module(exc)
        if missing is None:
            raise
        print(f"{command}: needs the server extra ({missing} is not installed): {INSTALL_HINT}", file=sys.stderr)
        return 2


def omgs(argv: list[str] | None = None) -> int:
    """``omgs``: :func:`omgs_engine.cli.main`."""
    return _run("omgs", "omgs_engine.cli", argv)


def omgs_server(argv: list[str] | None = None) -> int:
    """``omgs-server``: :func:`omgs_server.cli.main`."""
    return _run("omgs-server", "omgs_server.cli", argv)
