"""Large request buffers back to the OS once freed: glibc's mmap threshold fixed instead of its dynamic default.

glibc serves an allocation of at least the mmap threshold (128 KiB at start) with its own mapping, unmapped on
free. Its dynamic rule raises the threshold to the size of any mapped block that is freed (up to 32 MiB), so after
the first large body every 1 MB request buffer comes from the heap, where a long-lived small block above it keeps
the freed space from being trimmed: a server's RSS creeps with the traffic (the soak, docs/bench.md). Setting the
threshold once (PLANS_MALLOC_MMAP_THRESHOLD) turns the dynamic rule off: each large buffer is then a fresh mapping
whose pages fault in, which costs about a quarter of the throughput here, so it is off by default.
No effect, and no error, where the C library is not glibc."""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger("plans.memory")
M_MMAP_THRESHOLD = -3  # glibc's malloc.h parameter number


def fix_mmap_threshold(nbytes: int) -> bool:
    """Serve allocations of `nbytes` or more with their own mapping from now on; True if the C library took it."""
    if nbytes <= 0:
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    except (OSError, AttributeError):
        log.debug("no mallopt in this C library: the allocator keeps its own threshold")
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return mallopt(M_MMAP_THRESHOLD, nbytes) == 1
