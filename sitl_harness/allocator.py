"""Keep glibc from returning large numpy temporaries to the kernel after every tick.

The FCM allocates pair arrays of a few MB each tick. glibc serves blocks
above its mmap threshold with fresh ``mmap`` calls and unmaps them on free,
so every tick pays page faults for memory it just gave back. Raising the mmap
and trim thresholds keeps that memory in the heap for reuse; measured on the
batch benchmark it saves 15-25 % of a tick (docs/performance.md). Elsewhere
than glibc this is a no-op.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_THRESHOLD_BYTES = 256 * 1024 * 1024


def keep_freed_memory() -> bool:
    """Raise glibc's mmap/trim thresholds for this process; True if it took effect."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(name)
        return all(libc.mallopt(opt, _THRESHOLD_BYTES) == 1
                   for opt in (_M_MMAP_THRESHOLD, _M_TRIM_THRESHOLD, _M_TOP_PAD))
    return False
