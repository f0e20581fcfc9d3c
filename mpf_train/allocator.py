"""glibc's malloc tuned for PyTorch's large CPU temporaries (``tune_malloc: true``, the default).

By default glibc serves an allocation above its mmap threshold (128 KiB, raised dynamically up to
32 MiB) with fresh pages from the operating system and gives them back when it is freed, so every
large temporary (a 16 MB lane-encoder activation, a 14 MB distance matrix) pays one page fault
per 4 KiB page on first touch, on every call. :func:`tune_malloc` raises the mmap threshold to
64 MiB and the heap's trim threshold to 256 MiB (``mallopt``), so freed blocks stay in the heap
and the next call reuses them: the same values (PyTorch aligns every CPU buffer to 64 bytes
either way), fewer page faults, and up to 256 MiB of freed memory kept by the process. The
speed-up it gives is in ``docs/benchmarks.md``. The setting is the process's; it does nothing
outside glibc (macOS, musl), which :func:`tune_malloc` reports. This is what the allocators
PyTorch's CPU tuning guide recommends (jemalloc, tcmalloc) do, without a preloaded library.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 64 << 20  # bytes: blocks below this come from the heap
TRIM_THRESHOLD = 256 << 20  # bytes: free memory at the heap's top kept before returning it

_applied: dict | None = None


def tune_malloc() -> dict:
    """Set glibc's mmap and trim thresholds for this process (once; later calls return the first
    call's report). Returns ``{"applied": bool, "reason": str, "mmap_threshold": int,
    "trim_threshold": int}`` (bytes)."""
    global _applied
    if _applied is not None:
        return _applied
    report = {"applied": False, "reason": "", "mmap_threshold": MMAP_THRESHOLD, "trim_threshold": TRIM_THRESHOLD}
    if not sys.platform.startswith("linux"):
        report["reason"] = f"not glibc ({sys.platform})"
    else:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError) as err:  # musl has no mallopt
            report["reason"] = f"no mallopt in the C library ({err})"
        else:
            mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
            ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
            report.update(applied=ok, reason="" if ok else "mallopt refused the thresholds")
    _applied = report
    return report


__all__ = ["tune_malloc", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]
