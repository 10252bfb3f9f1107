"""Keep freed image buffers in the process's heap instead of handing them back at once.

glibc's malloc serves blocks above its mmap threshold (128 kB at first, raised as such
blocks are freed) with fresh pages from the kernel and trims the heap's top once more than
twice that is free. A loop that decodes a 512 px view, composes 336 px panels and encodes
them allocates and frees blocks of 0.1-0.8 MB all the time, so their pages were faulted in
anew: 40-110 page faults a query part, and 0.33-0.50 ms of kernel time a part against
0.14-0.22 ms with the thresholds fixed above those sizes (benchmarks/bench_query.py's
first figure, docs/scale.md). The process's peak memory did not move (68-69 MB).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, glibc's malloc.h
MMAP_THRESHOLD = 32 << 20  # blocks up to this come from the heap (glibc's own ceiling for its dynamic threshold)
TRIM_THRESHOLD = 64 << 20  # free memory kept at the heap's top before it is given back

_taken: bool | None = None  # None: not tried yet in this process


def keep_freed_buffers() -> bool:
    """Set the two thresholds, trying once per process (finding the C library can start a
    subprocess); True when glibc took them (False on other C libraries, which have no
    mallopt or other defaults, and where nothing changes)."""
    global _taken
    if _taken is None:
        _taken = _set_thresholds()
    return _taken


def _set_thresholds() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl has no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
