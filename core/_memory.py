"""Allocator tuning for the refiner's large temporary arrays.

glibc serves allocations above its mmap threshold (128 KiB, rising only
slowly) with fresh ``mmap`` pages and returns them to the system on free;
every VGA-sized temporary is then page-faulted in again on the next
evaluation. On virtual machines those faults cost more than the arithmetic
(measured here: a full-resolution cost evaluation 25 ms instead of 120 ms).
``keep_freed_memory()`` raises the mmap and trim thresholds once per process
so that freed blocks are reused. It changes only where memory comes from, not
what is computed; on other C libraries it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_done = False


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Raise glibc's mmap/trim thresholds (bytes) once; ``True`` if the C library took them."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl without mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(
        mallopt(_M_TRIM_THRESHOLD, trim_threshold))
    _done = ok
    return ok
