"""Keep freed memory in the process: glibc's default hands big blocks back to the kernel.

glibc serves an allocation above its mmap threshold with a fresh mapping and trims the heap
when its free top passes 128 kB, so a loop that allocates and frees the same large arrays
every step (a training batch's activations: 9 MB for conv1's output at batch 64; a camera
frame's buffers) takes those pages from the kernel again each time: a page fault and a
zeroed page per 4 kB. In the training loop that was 0.8 million page faults per 1,280
samples; with the thresholds below, 0.08 million, and about a fifth less system time (the
numbers are bit for bit the same: only where memory comes from changes). Every command sets
them once at start (rgdagger.cli.run_main), as the environment variables
``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` would.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
"""mallopt's parameter numbers (malloc.h)."""
MMAP_THRESHOLD = 32 << 20
"""Blocks up to this size come from the heap and go back to it (glibc's maximum, 32 MiB)."""
TRIM_THRESHOLD = 256 << 20
"""Free memory the heap keeps at its top before giving it back (a bound on what it holds)."""


@functools.cache
def keep_freed_memory() -> bool:
    """Set both thresholds once; False where the C library is not glibc (nothing changes)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
