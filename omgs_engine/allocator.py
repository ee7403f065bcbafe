"""glibc malloc settings for tensor workloads.

PyTorch on CPU allocates through malloc. With glibc's defaults a block over the (dynamic) mmap threshold is mapped
for each allocation and unmapped when freed, and the heap's top is trimmed back to the OS; a renderer that allocates
and frees the same ~3-30 MB arrays every iteration then page-faults its way through fresh zeroed pages each time
(700k minor faults in 30 training renders of 20k Gaussians, a quarter of the wall time). ``tune_allocator`` keeps
freed memory in the heap for reuse: blocks up to 32 MB (glibc's maximum) come from the heap, the top is trimmed only
above 1 GB of free space, and the heap grows in 64 MB steps. Measured on the 2-core machine (20k Gaussians at 160x120,
forward + backward): median 106-111 ms -> 82-86 ms, minor faults 700k -> 87k, peak RSS unchanged (433 MB).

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

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed value on 64-bit
TRIM_THRESHOLD = 1 << 30
TOP_PAD = 64 << 20

_done: bool | None = None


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
        ok = all(libc.mallopt(param, value) == 1 for param, value in (
            (M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD), (M_TOP_PAD, TOP_PAD)))
    except (OSError, AttributeError) as exc:
        log.debug("malloc tuning unavailable: %s", exc)
        return False
    _done = ok
    return ok


__all__ = ["tune_allocator"]
