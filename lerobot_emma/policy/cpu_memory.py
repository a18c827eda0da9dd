"""Keep freed memory in the process on CPU (glibc's `mallopt`), so a training step reuses the pages of the
step before.

glibc hands out large blocks (128 KiB and up, the threshold moving with use) as fresh `mmap` pages and
returns freed memory at the top of its heap to the kernel. A CPU training step allocates and frees the
same large tensors every step (the LM head's softmax chunks: about 120 MiB a step for the tiny Emma-X),
so each step faults in and zeroes tens of thousands of fresh pages. With blocks up to glibc's maximum
mmap threshold (32 MiB on 64-bit) served from the heap and the heap never trimmed, the second step
onwards reuses the first step's pages. The cost: the process keeps its peak heap.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1  # glibc's malloc.h
M_MMAP_THRESHOLD = -3
MAX_MMAP_THRESHOLD = 32 * 2**20  # glibc refuses more (HEAP_MAX_SIZE / 2 on 64-bit)
NEVER_TRIM = 2**31 - 1


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds (process-wide); False where the C library is not glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other C libraries have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MAX_MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, NEVER_TRIM))
