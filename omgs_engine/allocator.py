"""glibc malloc settings for tensor workloads.

PyTorch on CPU allocates through malloc. With glibc's defaults a block over the (dynamic) mmap threshold is mapped
for each allocation and unmapped when freed, and the heap's top is trimmed back to the OS; a renderer that allocates
and frees the same ~3-30 MB arrays every iteration then page-faults its way through fresh zeroed pages each time
(700k minor faults in 30 training renders of 20k Gaussians, a quarter of the wall time). ``tune_allocator`` keeps
freed memory in the heap for reuse: blocks up to 32 MB (glibc's maximum) come from the heap, the top is trimmed only
above 1 GB of free space, and the heap grows in 64 MB steps. Measured on the 2-core machine (20k Gaussians at 160x120,
forward + backward): median 106-111 ms -> 82-86 ms, minor faults 700k -> 87k, peak RSS unchanged (433 MB).

The same settings make each malloc arena keep up to 1 GB of freed memory, and glibc opens up to eight arenas per
core for a process with many threads (the server: one tracking, insertion, mapping and semantic thread per session,
plus the event loop's pool). The arenas are therefore capped at one per core (``M_ARENA_MAX``; at least 2;
``OMGS_MALLOC_ARENAS`` overrides, 0 leaves glibc's). The load matrix's 4 live + 2 upload sessions on the 2-core
machine, in two alternating pairs of runs (``benchmarks/results/load_matrix_60s_4live_*.json``, the cap set through
``MALLOC_ARENA_MAX=2``): the server's peak RSS 3,181 / 3,609 MiB with glibc's arenas, 2,094 / 2,244 MiB with two;
the live sessions' tracked frames varied more between the pairs (the machine's speed drifted) than between the
settings.

It is a process-wide setting, applied once by the entry points (``omgs``, ``omgs-server``, ``SlamSystem``, the
benchmarks); ``OMGS_MALLOC_TUNING=0`` leaves glibc's defaults. A no-op where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import platform

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -2, -3, -8  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed value on 64-bit
TRIM_THRESHOLD = 1 << 30
TOP_PAD = 64 << 20

_done: bool | None = None


def arena_max() -> int:
    """The arena cap: ``OMGS_MALLOC_ARENAS`` when set (0: glibc's own), else one per core, at least 2."""
    raw = os.environ.get("OMGS_MALLOC_ARENAS", "").strip()
    if raw:
        try:
            return max(0, int(raw))
        except ValueError:
            log.warning("OMGS_MALLOC_ARENAS=%r is not an integer; one arena per core", raw)
    return max(2, os.cpu_count() or 2)


def tune_allocator() -> bool:
    """Apply the settings above once per process; True when they are in effect."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if os.environ.get("OMGS_MALLOC_TUNING", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        params = [(M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD), (M_TOP_PAD, TOP_PAD)]
        arenas = arena_max()
        if arenas > 0:
            params.append((M_ARENA_MAX, arenas))
        ok = all(libc.mallopt(param, value) == 1 for param, value in params)
    except (OSError, AttributeError) as exc:
        log.debug("malloc tuning unavailable: %s", exc)
        return False
    _done = ok
    return ok


__all__ = ["tune_allocator"]
