"""Process-wide glibc malloc settings for the data readers (a process setting, so not in any one reader)."""

from __future__ import annotations

import ctypes
import os

_MALLOC_TUNED = False


def tune() -> bool:
    """Keep glibc from handing every episode-sized buffer back to the kernel (once per process; idempotent).

    One record is a whole episode (10+ MB with PNG cameras); reading and parsing it allocates a few buffers that
    size. glibc serves such blocks with fresh mmap pages and unmaps them on free (or trims the heap), so every
    read page-faults its way through zeroed memory: about as much kernel time as the decompression itself.
    Serving them from the heap and trimming only above 256 MB removes that; the cost is up to that much freed
    memory kept per process. Skipped when the user tunes malloc via MALLOC_MMAP_THRESHOLD_/MALLOC_TRIM_THRESHOLD_
    or on a libc without `mallopt` (musl, macOS). Returns whether it applied the settings.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return True
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    # 32 MiB is glibc's largest allowed mmap threshold on 64-bit hosts
    _MALLOC_TUNED = bool(mallopt(m_mmap_threshold, 32 << 20)) & bool(mallopt(m_trim_threshold, 256 << 20))
    return _MALLOC_TUNED
