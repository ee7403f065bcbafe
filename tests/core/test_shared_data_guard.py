"""The shared-data guard: a missing ../shared/data skips a test on a workstation and fails it under CI."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

# tests/conftest.py by path ("conftest" names a module in every test folder)
_spec = importlib.util.spec_from_file_location("omgs_tests_root_conftest", Path(__file__).parents[1] / "conftest.py")
_root = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_root)
in_ci, require_shared_data = _root.in_ci, _root.require_shared_data


def test_present_data_is_returned(tmp_path):
    assert require_shared_data(tmp_path) == tmp_path


def test_missing_data_skips_outside_ci(tmp_path, monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="not found"):
        require_shared_data(tmp_path / "nope")


@pytest.mark.parametrize("value", ["true", "1", "TRUE", "yes"])
def test_missing_data_fails_under_ci(tmp_path, monkeypatch, value):
    monkeypatch.setenv("CI", value)
    assert in_ci()
    with pytest.raises(pytest.fail.Exception, match="CI: the shared data not found"):
        require_shared_data(tmp_path / "nope")


def test_a_fixture_user_fails_under_ci_when_the_data_is_missing(tmp_path):
    """End to end: the repo's conftest with OMGS_SHARED_DATA pointing nowhere and CI=true; the test that takes the
    TUM fixture errors (fails), it is not skipped."""
    import os
    import shutil
    import subprocess
    import sys

    shutil.copy(Path(__file__).parents[1] / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_reads.py").write_text("def test_reads(tum_rpy_path):\n    assert tum_rpy_path.is_dir()\n")
    env = {**os.environ, "OMGS_SHARED_DATA": str(tmp_path / "missing"), "CI": "true"}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rA", str(tmp_path)],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "1 error" in r.stdout and "skipped" not in r.stdout and "CI: the shared TUM sequence not found" in r.stdout
