import os
import platform
import subprocess
import sys

import pytest

from omgs_engine import allocator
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


class _FakeLibc:
    """Records mallopt calls; answers 1 (accepted) unless the parameter is in ``refuse``."""

    def __init__(self, refuse=()):
        self.calls: list[tuple[int, int]] = []
        self.refuse = set(refuse)

    def mallopt(self, param, value):
        self.calls.append((param, value))
        return 0 if param in self.refuse else 1


@pytest.fixture
def fake_libc(monkeypatch):
    """A fresh, un-applied allocator module whose C library is a recorder (glibc assumed)."""
    lib = _FakeLibc()
    monkeypatch.setattr(allocator, "_done", None)
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name: lib)
    monkeypatch.setattr(allocator.platform, "system", lambda: "Linux")
    monkeypatch.setattr(allocator.platform, "libc_ver", lambda: ("glibc", "2.36"))
    monkeypatch.delenv("OMGS_MALLOC_TUNING", raising=False)
    return lib


def test_tuning_sets_the_glibc_parameters_once(fake_libc, monkeypatch):
    monkeypatch.delenv("OMGS_MALLOC_ARENAS", raising=False)
    monkeypatch.setattr(allocator.os, "cpu_count", lambda: 2)
    assert tune_allocator() is True
    expected = {(allocator.M_MMAP_THRESHOLD, 32 << 20), (allocator.M_TRIM_THRESHOLD, 1 << 30),
                (allocator.M_TOP_PAD, 64 << 20), (allocator.M_ARENA_MAX, 2)}
    assert set(fake_libc.calls) == expected and len(fake_libc.calls) == 4
    assert tune_allocator() is True
    assert len(fake_libc.calls) == 4  # the second call is answered from the first, mallopt is not called again


@pytest.mark.parametrize(("env", "cores", "want"), [(None, 16, 16), (None, 1, 2), ("3", 16, 3), ("0", 16, None),
                                                    ("many", 4, 4)])
def test_the_arena_cap_is_one_per_core_unless_told(fake_libc, monkeypatch, env, cores, want):
    if env is None:
        monkeypatch.delenv("OMGS_MALLOC_ARENAS", raising=False)
    else:
        monkeypatch.setenv("OMGS_MALLOC_ARENAS", env)
    monkeypatch.setattr(allocator.os, "cpu_count", lambda: cores)
    assert tune_allocator() is True
    arenas = [v for p, v in fake_libc.calls if p == allocator.M_ARENA_MAX]
    assert arenas == ([] if want is None else [want])


@pytest.mark.parametrize("value", ["0", "false", "off", " No "])
def test_switched_off_calls_nothing(fake_libc, monkeypatch, value):
    monkeypatch.setenv("OMGS_MALLOC_TUNING", value)
    assert tune_allocator() is False
    assert fake_libc.calls == []


def test_a_refused_parameter_reports_false(fake_libc):
    fake_libc.refuse = {allocator.M_TRIM_THRESHOLD}
    assert tune_allocator() is False
    assert tune_allocator() is False


def test_not_glibc_is_a_no_op(fake_libc, monkeypatch):
    monkeypatch.setattr(allocator.platform, "libc_ver", lambda: ("", ""))
    assert tune_allocator() is False
    assert fake_libc.calls == []
