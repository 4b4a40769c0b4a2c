"""Process-level settings for speed on the CPU.

glibc hands every freed block above ``M_MMAP_THRESHOLD`` (128 KiB by default, adapted
upwards to at most 32 MiB) back to the kernel, so the large temporaries of
batched tensor code are page-faulted in afresh on every call. Raising the
thresholds keeps freed memory in the process for reuse. The CLI and benchmark
scripts call :func:`keep_freed_memory`; a library import changes nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Ask glibc malloc to keep freed blocks up to ``threshold_bytes``; False where not glibc."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(threshold_bytes)) == 1
        ok &= libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2 * threshold_bytes - 1)) == 1
    except (OSError, AttributeError):
        return False
    log.debug("malloc keeps freed blocks up to %d bytes: %s", threshold_bytes, ok)
    return bool(ok)
