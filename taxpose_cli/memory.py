"""The process's allocator: keep freed memory mapped, so that every training step does not page-fault it in again.

glibc's malloc gives allocations above 128 KB-32 MB their own ``mmap`` and returns them to the kernel when
freed, and trims the heap's free top. The network allocates the same few hundred large tensors every step;
each comes back as fresh zero pages, and the kernel faults them in one 4 KiB page at a time: about 150,000 page
faults and 0.4-1.2 s of system time per NDF-sized training step on the 2-core development machine (measured
with ``getrusage``). Raising both thresholds keeps freed blocks in the heap for the next step (34 faults and
0.04 s a step); the price is that the process keeps its peak memory until it exits, which it reaches anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
_MMAP_THRESHOLD = 1 << 30  # only allocations above 1 GiB get their own mapping
_TRIM_THRESHOLD = 2**31 - 1  # keep up to 2 GiB of free heap top


def keep_freed_memory() -> bool:
    """Set glibc's thresholds (Linux only; elsewhere nothing). True if they were set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
