"""A real headless Chromium for the viewer tests: Debian's ``chromium`` driven by Playwright for Python.

``scripts/test.sh`` runs ``scripts/ensure_chromium.sh`` first, which installs the package when missing. Without a
browser these tests skip, except under ``CI=true``, where they fail (CI must run them)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage"]

#: screenshots of the viewer tests land here (git-ignored; README "Tests")
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "viewer"


def _missing(what: str):
    if os.environ.get("CI") == "true":
        pytest.fail(f"{what} (CI=true: the viewer tests must run; scripts/ensure_chromium.sh installs chromium)")
    pytest.skip(f"{what}: run scripts/ensure_chromium.sh and pip install -e .[dev]")


def chromium_path() -> str:
    path = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None)
    if path is None:
        _missing("Debian's chromium is not installed")
    return path


def launch(user_data_dir: Path):
    """(playwright, context): a fresh persistent context (its own profile folder) on the system Chromium."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright is not installed")
    exe = chromium_path()
    pw = sync_playwright().start()
    try:
        ctx = pw.chromium.launch_persistent_context(str(user_data_dir), executable_path=exe, headless=True,
                                                    args=CHROMIUM_ARGS, viewport={"width": 1280, "height": 1100},
                                                    device_scale_factor=1, has_touch=True)
    except BaseException:
        pw.stop()
        raise
    return pw, ctx
