"""Process-wide settings that make PyTorch on a CPU faster, applied by training and evaluation."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_KEEP = 2**31 - 1


@functools.cache
def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the kernel.

    glibc serves every allocation above 32 MB with its own mmap and unmaps it when freed, so a
    training step that allocates the same large activations and gradients each time page-faults
    all of them in again: at the paper preset that is ~8% of a bf16 step on the reference CPU,
    for no gain in peak memory (measured 3.80 GiB either way). Only the allocator's policy
    changes; returns whether it applied (glibc on Linux only).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other C libraries have no mallopt
        return False
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _KEEP))
