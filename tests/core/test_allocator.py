import os
import platform
import subprocess
import sys

import pytest

from omgs_engine.allocator import tune_allocator

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def _run(env_value: str | None) -> str:
    env = dict(os.environ)
    env.pop("OMGS_MALLOC_TUNING", None)
    if env_value is not None:
        env["OMGS_MALLOC_TUNING"] = env_value
    code = "from omgs_engine.allocator import tune_allocator as t; print(t(), t())"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_tuning_applies_once_and_can_be_switched_off():
    assert _run(None).split() == ["True", "True"]  # applied, and the second call reports the same
    assert _run("0").split() == ["False", "False"]


def test_tune_allocator_is_idempotent_in_process():
    assert tune_allocator() == tune_allocator()
