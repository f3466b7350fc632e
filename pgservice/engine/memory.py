"""Memory for the trainer's large short-lived tensors: freed blocks kept for the next update.

An update allocates activations of tens of MB and frees them again. glibc serves such
blocks with mmap and returns them to the kernel on free, so every update page-faults its
buffers in anew: measured as about 40% of an update's time on CartPole (benchmarks/RESULTS.md).
Raising the mmap and trim thresholds keeps freed memory in the process for the next update.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_THRESHOLD = 1 << 30  # 1 GiB: blocks below this come from the heap and stay there when freed
_done = False


def keep_freed_memory() -> bool:
    """Ask glibc to keep freed memory for reuse. Returns False where that is not possible."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, _THRESHOLD) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, 2 * _THRESHOLD) == 1
    except (OSError, AttributeError):
        return False
    _done = ok
    return ok
