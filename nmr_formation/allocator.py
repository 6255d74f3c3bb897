"""glibc malloc settings for the processes that run the vectorised engines (`sim`, `sweep`, benchmarks).

A sample of a vectorised fleet allocates and frees a few dozen arrays of (stages x robots), 100 kB to a
few MB each.  glibc serves blocks above M_MMAP_THRESHOLD (128 kB at start) with a fresh mmap and returns
freed heap above M_TRIM_THRESHOLD to the kernel, so every such temporary is page-faulted in again until
glibc raises its thresholds itself (a 200-case sweep: 243,000 page faults, 15,000 with these settings;
README, "Memory reuse").  `keep_freed_memory` raises both thresholds at once, so the process
keeps and reuses its freed memory (its peak stays what the run needs).  Only where glibc is the C library
(elsewhere, nothing happens); process-wide, so it is called by the commands that own their process
(`nmr-formation sim`, a sweep's chunks) and the benchmarks, never on import.
"""
from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024       # glibc's largest (DEFAULT_MMAP_THRESHOLD_MAX on 64-bit)
TRIM_THRESHOLD = 256 * 1024 * 1024      # freed heap kept before any is returned to the kernel

_done = False


def keep_freed_memory() -> bool:
    """Set the thresholds once per process; True if glibc took them."""
    global _done
    if _done:
        return True
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _done
