"""Process memory settings for CPU training, and how much memory the system has left.

A NeRF mapper step allocates and frees some 100 MB of activations and gradients in blocks of
10-50 MB.  glibc's ``malloc`` serves blocks that large with ``mmap`` and unmaps them on ``free``, so
every step faulted its memory in again: on the 2-core development machine, 25 000 page faults and
54 ms of kernel time in a 400 ms single-threaded step.  :func:`keep_freed_memory` raises glibc's
mmap and trim thresholds so that freed blocks stay in the heap for the next step (a few hundred
faults per step after the first); the price is that the process keeps its peak memory until it exits.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's <malloc.h> parameter numbers
MMAP_THRESHOLD = 1 << 30
"""Blocks below this come from the heap and are kept there when freed."""
TRIM_THRESHOLD = 2**31 - 1
"""Free memory at the heap's top is returned to the OS only beyond this."""

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Keep freed blocks in the heap (glibc on Linux; elsewhere nothing happens).  Returns whether
    the setting is in force; idempotent."""
    global _applied
    if _applied is None:
        _applied = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                _applied = bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
                    libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
                )
            except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
                _applied = False
        log.debug("keep_freed_memory: %s", "in force" if _applied else "unavailable")
    return _applied


def available_memory_bytes() -> int | None:
    """The memory the system can still give processes without swapping (Linux's ``MemAvailable``),
    or None where that is not known (other systems)."""
    try:
        with open("/proc/meminfo") as meminfo:
            lines = meminfo.readlines()
    except OSError:  # no /proc: not Linux
        return None
    return next((int(line.split()[1]) * 1024 for line in lines if line.startswith("MemAvailable:")), None)
